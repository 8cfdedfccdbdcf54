use curio_proto::{ActionMode, EpisodeSpec, GaussianSnapshot, LeasePolicy, PolicySnapshot, Results};
use curio_worker::{EpisodeRunner, make_env};

use super::*;

fn gaussian(shift: f64) -> PolicySnapshot {
    PolicySnapshot::Gaussian(GaussianSnapshot {
        mean: vec![0.1 + shift, -0.2, 0.3],
        chol: vec![0.4, 0.0, 0.0, 0.1, 0.3, 0.0, 0.0, 0.0, 0.2],
    })
}

/// `trials` trials of `episodes` toy episodes each, at iteration 3; trial t
/// uses policy t, the last episode of each trial runs the mean.
fn batch(trials: u32, episodes: u64) -> EpisodeBatch {
    let mut specs = Vec::new();
    for trial in 0..trials {
        for episode in 0..episodes {
            specs.push(EpisodeSpec {
                trial,
                iteration: 3,
                episode,
                context: vec![0.1 * episode as f64 - 0.5, 0.2 * f64::from(trial) - 0.3],
                policy: trial,
                mode: if episode + 1 == episodes { ActionMode::Mean } else { ActionMode::Sample },
            });
        }
    }
    EpisodeBatch {
        seed: 11,
        policies: (0..trials).map(|t| gaussian(0.1 * f64::from(t))).collect(),
        episodes: specs,
    }
}

/// What running the batch in process gives, ordered by `(trial, episode)`.
fn reference(b: &EpisodeBatch) -> Vec<EpisodeResult> {
    let mut runner = EpisodeRunner::new(make_env("toy").unwrap());
    let mut out = runner.run(b, &b.episodes);
    out.sort_by_key(|r| (r.trial, r.episode));
    out
}

fn shape() -> TaskShape {
    TaskShape::of(make_env("toy").unwrap().as_ref())
}

fn hello(capacity: u32) -> Hello {
    curio_worker::runtime::hello(make_env("toy").unwrap().as_ref(), "host-a", capacity, false)
}

fn join(pool: &mut LeasePool, capacity: u32) -> WorkerId {
    pool.hello(&hello(capacity), &shape()).unwrap().worker_id
}

/// The correct results of a lease's episodes, looked up in the reference.
fn correct(reference: &[EpisodeResult], lease: &Lease) -> Vec<EpisodeResult> {
    lease
        .episodes
        .iter()
        .map(|e| reference.iter().find(|r| r.trial == lease.trial && r.episode == e.episode).unwrap().clone())
        .collect()
}

fn msg(worker: WorkerId, lease: &Lease, results: Vec<EpisodeResult>) -> Results {
    Results { worker_id: worker, lease_id: lease.lease_id, learner_token: TOKEN, results }
}

/// The learner token of every pool built by [`pool`].
const TOKEN: u64 = 0x70c3;

fn pool(b: &EpisodeBatch, settings: LeaseSettings) -> LeasePool {
    LeasePool::new(b.clone(), LeaseSettings { learner_token: TOKEN, ..settings }).unwrap()
}

#[test]
fn settings_are_validated() {
    assert_eq!(LeaseSettings::default().validate(), Ok(()));
    let bad = [
        LeaseSettings { run_id: String::new(), ..LeaseSettings::default() },
        LeaseSettings { lease_deadline_ms: 0, ..LeaseSettings::default() },
        LeaseSettings { max_episodes_per_lease: 0, ..LeaseSettings::default() },
        LeaseSettings { max_episodes_per_lease: MAX_EPISODES as u32 + 1, ..LeaseSettings::default() },
    ];
    for s in bad {
        let err = LeasePool::new(batch(1, 2), s).unwrap_err();
        assert!(matches!(err, LeaseError::Setting { .. }), "{err}");
    }
}

#[test]
fn a_batch_with_a_repeated_episode_is_refused() {
    let mut b = batch(1, 3);
    b.episodes[2].episode = 0;
    let err = LeasePool::new(b, LeaseSettings::default()).unwrap_err();
    assert_eq!(err, LeaseError::DuplicateEpisode { trial: 0, episode: 0 });
}

#[test]
fn a_mismatched_worker_is_refused_with_every_reason() {
    let mut pool = pool(&batch(1, 2), LeaseSettings { run_id: "r1".to_owned(), ..LeaseSettings::default() });
    let wrong = Hello {
        protocol_version: PROTOCOL_VERSION + 1,
        task_id: "reaching".to_owned(),
        context_dim: 3,
        action_dim: 20,
        capacity: 0,
        ..hello(1)
    };
    let refusal = pool.hello(&wrong, &shape()).unwrap_err();
    assert_eq!(refusal.run_id, "r1");
    assert_eq!(
        refusal.reasons[..4],
        [
            RefusalReason::ProtocolVersion { expected: PROTOCOL_VERSION, actual: PROTOCOL_VERSION + 1 },
            RefusalReason::TaskId { expected: "toy".to_owned(), actual: "reaching".to_owned() },
            RefusalReason::ContextDim { expected: 2, actual: 3 },
            RefusalReason::ActionDim { expected: 3, actual: 20 },
        ]
    );
    assert!(matches!(&refusal.reasons[4], RefusalReason::Other(s) if s.contains("capacity")));
    assert_eq!(refusal.reasons.len(), 5);
    // One mismatch, one reason.
    let refusal = pool.hello(&Hello { action_dim: 2, ..hello(4) }, &shape()).unwrap_err();
    assert_eq!(refusal.reasons, [RefusalReason::ActionDim { expected: 3, actual: 2 }]);
    assert_eq!(pool.progress().workers, 0);

    // Same dimensions, other boxes: refused with both, bit for bit.
    let mut other = hello(4);
    other.context_box =
        curio_proto::bounds::BoxBounds::new(vec![-1.0, -1.0], vec![1.0, 1.0 + f64::EPSILON]).unwrap();
    other.action_bounds = Some(curio_proto::bounds::BoxBounds::new(vec![-1.0; 3], vec![1.0; 3]).unwrap());
    let refusal = pool.hello(&other, &shape()).unwrap_err();
    assert_eq!(
        refusal.reasons,
        [
            RefusalReason::ContextBox {
                expected: "[-1, 1] × [-1, 1]".to_owned(),
                actual: "[-1, 1] × [-1, 1.0000000000000002]".to_owned()
            },
            RefusalReason::ActionBounds {
                expected: "none".to_owned(),
                actual: "[-1, 1] × [-1, 1] × [-1, 1]".to_owned()
            },
        ]
    );
    assert_eq!(
        refusal.reasons[1].to_string(),
        "the run's action bounds are none, the worker's [-1, 1] × [-1, 1] × [-1, 1]"
    );

    let welcome = pool.hello(&hello(1000), &shape()).unwrap();
    assert_eq!(welcome.run_id, "r1");
    assert_eq!(welcome.accepted_capacity, 64, "capped at max_episodes_per_lease");
    let other = pool.hello(&hello(2), &shape()).unwrap();
    assert_ne!(other.worker_id, welcome.worker_id);
    assert_eq!(other.accepted_capacity, 2);
}

#[test]
fn requests_grant_the_lowest_episodes_one_lease_per_trial_up_to_free_capacity() {
    let b = batch(2, 5);
    let reference = reference(&b);
    let mut pool = pool(&b, LeaseSettings { lease_deadline_ms: 500, ..LeaseSettings::default() });
    let w = join(&mut pool, 8);
    let leases = pool.request(w, 100, 10);
    assert_eq!(leases.len(), 2);
    assert_eq!((leases[0].trial, leases[0].iteration, leases[0].seed), (0, 3, 11));
    assert_eq!(leases[0].episodes.iter().map(|e| e.episode).collect::<Vec<_>>(), [0, 1, 2, 3, 4]);
    assert_eq!(leases[1].trial, 1);
    assert_eq!(leases[1].episodes.iter().map(|e| e.episode).collect::<Vec<_>>(), [0, 1, 2]);
    for (l, t) in leases.iter().zip([0, 1]) {
        assert_eq!(l.deadline_ms, 500);
        assert_eq!(l.policies, [LeasePolicy::Inline(b.policies[t].clone())], "one inline snapshot per lease");
        assert!(l.episodes.iter().all(|e| e.policy == 0));
    }
    assert_eq!(leases[0].episodes[4].mode, ActionMode::Mean);
    assert!(pool.request(w, 8, 11).is_empty(), "the worker's capacity is in use");
    let p = pool.progress();
    assert_eq!((p.queued, p.leased, p.active_leases, p.complete), (2, 8, 2, 0));

    let out = pool.results(w, &msg(w, &leases[1], correct(&reference, &leases[1])), 0);
    assert_eq!(out, ResultsOutcome { accepted: 3, ..ResultsOutcome::default() });
    let more = pool.request(w, 8, 12);
    assert_eq!(more.len(), 1);
    assert_eq!(more[0].episodes.iter().map(|e| e.episode).collect::<Vec<_>>(), [3, 4]);
    assert!(!pool.is_complete());
    assert!(matches!(pool.take_results(), Err(LeaseError::Incomplete { complete: 3, total: 10 })));
    for l in [&leases[0], &more[0]] {
        assert_eq!(pool.results(w, &msg(w, l, correct(&reference, l)), 0).accepted, l.episodes.len());
    }
    assert!(pool.is_complete());
    assert_eq!(pool.into_results().unwrap(), reference);
}

#[test]
fn an_expired_lease_is_re_leased_and_its_late_result_still_counts_once() {
    let b = batch(1, 4);
    let reference = reference(&b);
    let mut pool = pool(&b, LeaseSettings { lease_deadline_ms: 100, ..LeaseSettings::default() });
    let slow = join(&mut pool, 4);
    let fast = join(&mut pool, 4);
    let first = pool.request(slow, 4, 0).remove(0);
    assert!(pool.expire(99).is_empty(), "not yet due");
    let expired = pool.expire(100);
    assert_eq!(
        expired,
        [Expired { lease: first.lease_id, worker: slow, deadline_ms: 100, newly_suspected: true }]
    );
    assert!(pool.expire(1000).is_empty(), "expires once");
    let second = pool.request(fast, 2, 100).remove(0);
    assert_eq!(second.episodes, first.episodes[..2]);

    // The slow worker's late results: all four count, the fast worker's
    // copies of episodes 0 and 1 are duplicates.
    let late = pool.results(slow, &msg(slow, &first, correct(&reference, &first)), 0);
    assert_eq!(late, ResultsOutcome { accepted: 4, ..ResultsOutcome::default() });
    assert!(pool.is_complete(), "the late results took episodes 2 and 3 off the queue");
    let dup = pool.results(fast, &msg(fast, &second, correct(&reference, &second)), 0);
    assert_eq!(dup.stale, 2, "every episode of the lease is finished");
    let p = pool.progress();
    assert_eq!((p.leases_expired, p.requeued, p.accepted, p.rejected), (1, 4, 4, 0));
    assert_eq!((p.active_leases, p.leased, p.queued), (0, 0, 0));
    assert!(pool.quarantine_reason(slow).is_none(), "expiry is no fault");
    assert_eq!(pool.into_results().unwrap(), reference);
}

#[test]
fn duplicates_within_a_live_lease_are_dropped_and_the_first_wins() {
    let b = batch(1, 3);
    let reference = reference(&b);
    let mut pool = pool(&b, LeaseSettings { lease_deadline_ms: 10, ..LeaseSettings::default() });
    let a = join(&mut pool, 3);
    let c = join(&mut pool, 3);
    let la = pool.request(a, 3, 0).remove(0);
    pool.expire(10);
    let lc = pool.request(c, 3, 10).remove(0);
    let part = correct(&reference, &lc)[..1].to_vec();
    assert_eq!(pool.results(c, &msg(c, &lc, part.clone()), 0).accepted, 1);
    let twice = pool.results(c, &msg(c, &lc, [part.clone(), part].concat()), 0);
    assert_eq!(twice, ResultsOutcome { duplicates: 2, ..ResultsOutcome::default() });
    let late = pool.results(a, &msg(a, &la, correct(&reference, &la)), 0);
    assert_eq!(late, ResultsOutcome { accepted: 2, duplicates: 1, ..ResultsOutcome::default() });
    assert_eq!(pool.into_results().unwrap(), reference);
}

#[test]
fn a_dead_or_departed_worker_s_leases_go_back_at_once() {
    let b = batch(2, 3);
    let reference = reference(&b);
    let mut pool = pool(&b, LeaseSettings::default());
    let doomed = join(&mut pool, 4);
    let leaver = join(&mut pool, 2);
    let other = join(&mut pool, 6);
    let lost = pool.request(doomed, 4, 0);
    let gone = pool.request(leaver, 2, 0);
    // The dead worker reported one episode before it died.
    let first = correct(&reference, &lost[0])[..1].to_vec();
    assert_eq!(pool.results(doomed, &msg(doomed, &lost[0], first), 0).accepted, 1);
    assert_eq!(pool.dead(doomed), lost.iter().map(|l| l.lease_id).collect::<Vec<_>>());
    assert_eq!(pool.leave(leaver), [gone[0].lease_id]);
    assert!(pool.dead(doomed).is_empty(), "already gone");
    assert!(pool.request(doomed, 4, 1).is_empty() && pool.request(leaver, 4, 1).is_empty());
    let p = pool.progress();
    assert_eq!((p.workers, p.queued, p.complete, p.leases_revoked), (1, 5, 1, 3));
    let again = pool.request(other, 6, 1);
    let episodes: Vec<(u32, u64)> =
        again.iter().flat_map(|l| l.episodes.iter().map(move |e| (l.trial, e.episode))).collect();
    assert_eq!(episodes, [(0, 1), (0, 2), (1, 0), (1, 1), (1, 2)], "all but the reported one");
    for l in &again {
        assert_eq!(pool.results(other, &msg(other, l, correct(&reference, l)), 0).accepted, l.episodes.len());
    }
    assert_eq!(pool.into_results().unwrap(), reference);
}

#[test]
fn bad_results_are_rejected_with_a_reason_and_their_episode_re_queued() {
    let b = batch(1, 8);
    let reference = reference(&b);
    let mut pool = pool(&b, LeaseSettings { bad_results_before_quarantine: 100, ..LeaseSettings::default() });
    let w = join(&mut pool, 8);
    let other = join(&mut pool, 8);
    let lease = pool.request(w, 8, 0).remove(0);
    let good = correct(&reference, &lease);
    let mut bad = good.clone();
    if let Ok(o) = &mut bad[0].outcome {
        o.reward = f64::NAN;
    }
    bad[1].action.pop();
    bad[2].action[0] = f64::INFINITY;
    bad[3].outcome = Err(EpisodeFailure::UnknownPolicy(0));
    bad[4].episode = 99;
    bad[5].iteration = 4;
    if let Ok(o) = &mut bad[6].outcome {
        o.diagnostics[0] = f64::NAN;
    }
    let out = pool.results(w, &msg(w, &lease, bad[..7].to_vec()), 0);
    let reasons: Vec<RejectReason> = out.rejected.iter().map(|r| r.reason.clone()).collect();
    assert_eq!(
        reasons,
        [
            RejectReason::NonFinite { field: "reward" },
            RejectReason::ActionLength { expected: 3, got: 2 },
            RejectReason::NonFinite { field: "action" },
            RejectReason::UnknownPolicy(0),
            RejectReason::NotInLease,
            RejectReason::NotInLease,
            RejectReason::NonFinite { field: "diagnostics" },
        ]
    );
    assert_eq!(out.rejected[4].episode, 99);
    assert_eq!(out.accepted, 0);
    // Episodes 0, 1, 2, 3 and 6 went back to the queue; 4 and 5 are still
    // the worker's (their results named other episodes).
    let p = pool.progress();
    assert_eq!((p.queued, p.leased, p.rejected), (5, 3, 7));
    let re = pool.request(other, 8, 1).remove(0);
    assert_eq!(re.episodes.iter().map(|e| e.episode).collect::<Vec<_>>(), [0, 1, 2, 3, 6]);

    // Someone else's lease, or a forged sender id: rejected, nothing moves.
    let foreign = pool.results(other, &msg(other, &lease, good[4..6].to_vec()), 0);
    assert_eq!(foreign.rejected[0].reason, RejectReason::NotHolder { holder: w.0 });
    let forged = pool.results(other, &msg(w, &lease, good[4..6].to_vec()), 0);
    assert_eq!(forged.rejected[1].reason, RejectReason::WrongSender { claimed: w.0 });
    assert_eq!(pool.progress().leased, 8);

    assert_eq!(pool.results(w, &msg(w, &lease, good[4..].to_vec()), 0).accepted, 4);
    let rest = pool.results(other, &msg(other, &re, correct(&reference, &re)), 0);
    assert_eq!(rest.accepted, 4, "episode 6 already came back from the first worker");
    assert_eq!(rest.duplicates, 1);
    assert_eq!(pool.into_results().unwrap(), reference);
}

#[test]
fn failures_that_depend_only_on_the_spec_are_results() {
    let b = batch(1, 3);
    let mut pool = pool(&b, LeaseSettings { bad_results_before_quarantine: 0, ..LeaseSettings::default() });
    let w = join(&mut pool, 3);
    let lease = pool.request(w, 3, 0).remove(0);
    let failed = |episode: u64, action: Vec<f64>, failure: EpisodeFailure| EpisodeResult {
        trial: 0,
        iteration: 3,
        episode,
        action,
        outcome: Err(failure),
    };
    let results = vec![
        failed(0, vec![0.0, 5.0, 0.0], EpisodeFailure::Environment("action outside the box".to_owned())),
        failed(1, Vec::new(), EpisodeFailure::Sampling("singular covariance".to_owned())),
        failed(2, vec![0.0, 0.5, 0.0], EpisodeFailure::NonFinite("reward is NaN".to_owned())),
    ];
    let out = pool.results(w, &msg(w, &lease, results.clone()), 0);
    assert_eq!(out, ResultsOutcome { accepted: 3, ..ResultsOutcome::default() });
    assert_eq!(pool.into_results().unwrap(), results);
}

#[test]
fn more_than_n_bad_results_quarantine_the_worker_and_re_lease_its_episodes() {
    let b = batch(2, 4);
    let reference = reference(&b);
    let mut pool = pool(&b, LeaseSettings { bad_results_before_quarantine: 2, ..LeaseSettings::default() });
    let bad = join(&mut pool, 8);
    let good = join(&mut pool, 8);
    let leases = pool.request(bad, 8, 0);
    let mut garbage = correct(&reference, &leases[0]);
    for r in &mut garbage {
        r.action.push(0.0);
    }
    let out = pool.results(bad, &msg(bad, &leases[0], garbage[..2].to_vec()), 0);
    assert_eq!((out.rejected.len(), out.quarantined.clone()), (2, None), "two are tolerated");
    let out = pool.results(bad, &msg(bad, &leases[0], garbage[2..].to_vec()), 0);
    assert_eq!(out.rejected.len(), 1);
    assert_eq!(out.stale, 1, "the rest of the message is dropped");
    let why = out.quarantined.expect("the third bad result quarantines");
    assert!(why.contains("3 bad results") && why.contains("more than the 2 tolerated"), "{why}");
    assert_eq!(pool.quarantine_reason(bad), Some(why.as_str()));
    assert!(pool.request(bad, 8, 1).is_empty());
    let p = pool.progress();
    assert_eq!((p.quarantined, p.workers, p.queued, p.leased, p.leases_revoked), (1, 1, 8, 0, 2));
    // Its later results, good or not, are dropped without effect.
    let late = pool.results(bad, &msg(bad, &leases[1], correct(&reference, &leases[1])), 0);
    assert_eq!(late, ResultsOutcome { stale: 4, ..ResultsOutcome::default() });
    let again = pool.request(good, 8, 2);
    assert_eq!(again.iter().map(|l| l.episodes.len()).sum::<usize>(), 8);
    for l in &again {
        assert_eq!(pool.results(good, &msg(good, l, correct(&reference, l)), 0).accepted, l.episodes.len());
    }
    assert_eq!(pool.into_results().unwrap(), reference);
}

#[test]
fn stale_results_are_dropped_without_penalty() {
    let b = batch(1, 2);
    let reference = reference(&b);
    let mut pool = pool(&b, LeaseSettings { bad_results_before_quarantine: 0, ..LeaseSettings::default() });
    let w = join(&mut pool, 2);
    let lease = pool.request(w, 2, 0).remove(0);
    let good = correct(&reference, &lease);
    let unknown_lease =
        Results { worker_id: w, lease_id: LeaseId(999), learner_token: TOKEN, results: good.clone() };
    assert_eq!(pool.results(w, &unknown_lease, 0).stale, 2);
    assert_eq!(pool.results(WorkerId(999), &msg(WorkerId(999), &lease, good.clone()), 0).stale, 2);
    assert_eq!(pool.results(w, &msg(w, &lease, good.clone()), 0).accepted, 2);
    assert_eq!(pool.results(w, &msg(w, &lease, good.clone()), 0).stale, 2, "the lease is finished");
    assert!(pool.quarantine_reason(w).is_none());
    assert_eq!(pool.progress().stale, 6);
    assert_eq!(pool.into_results().unwrap(), reference);
}

#[test]
fn rounds_keep_workers_and_never_reuse_lease_ids() {
    let b = batch(1, 2);
    let reference = reference(&b);
    let mut pool = pool(&b, LeaseSettings::default());
    let w = join(&mut pool, 4);
    let old = pool.request(w, 4, 0).remove(0);
    assert!(matches!(pool.start_round(batch(1, 3)), Err(LeaseError::Incomplete { .. })));
    assert_eq!(pool.results(w, &msg(w, &old, correct(&reference, &old)), 0).accepted, 2);
    assert_eq!(pool.take_results().unwrap(), reference);
    assert!(pool.is_complete() && pool.take_results().unwrap().is_empty());

    let next = batch(1, 3);
    pool.start_round(next.clone()).unwrap();
    assert_eq!(pool.results(w, &msg(w, &old, correct(&reference, &old)), 0).stale, 2);
    let lease = pool.request(w, 4, 5).remove(0);
    assert!(lease.lease_id > old.lease_id);
    assert_eq!(lease.episodes.len(), 3);
    let next_reference = self::reference(&next);
    assert_eq!(pool.results(w, &msg(w, &lease, correct(&next_reference, &lease)), 0).accepted, 3);
    assert_eq!(pool.into_results().unwrap(), next_reference);
}

#[test]
fn an_episode_naming_a_missing_policy_gets_the_in_process_failure() {
    let mut b = batch(1, 3);
    b.episodes[1].policy = 7;
    let reference = reference(&b);
    assert_eq!(reference[1].outcome, Err(EpisodeFailure::UnknownPolicy(7)));
    let mut pool = pool(&b, LeaseSettings::default());
    assert_eq!(pool.progress().complete, 1);
    let w = join(&mut pool, 4);
    let lease = pool.request(w, 4, 0).remove(0);
    assert_eq!(lease.episodes.iter().map(|e| e.episode).collect::<Vec<_>>(), [0, 2]);
    pool.results(w, &msg(w, &lease, correct(&reference, &lease)), 0);
    assert_eq!(pool.into_results().unwrap(), reference);
}

#[test]
fn an_empty_batch_is_complete_at_once() {
    let pool = LeasePool::new(
        EpisodeBatch { seed: 1, policies: Vec::new(), episodes: Vec::new() },
        LeaseSettings::default(),
    )
    .unwrap();
    assert!(pool.is_complete());
    assert!(pool.into_results().unwrap().is_empty());
}

#[test]
fn queued_held_and_active_follow_grants_results_and_departures() {
    let b = batch(2, 5);
    let expected = reference(&b);
    let mut p = pool(&b, LeaseSettings::default());
    let (a, c) = (join(&mut p, 4), join(&mut p, 8));
    assert_eq!((p.queued(), p.held(a), p.held(c)), (10, 0, 0));
    assert!(p.is_active(a) && p.is_active(c) && !p.is_active(WorkerId(99)));
    let leases = p.request(a, 4, 0);
    assert_eq!((p.queued(), p.held(a)), (6, 4));
    // Asking again grants only the capacity left.
    assert!(p.request(a, 4, 0).is_empty());
    let first = &leases[0];
    let part = correct(&expected, first)[..2].to_vec();
    p.results(a, &msg(a, first, part), 0);
    assert_eq!(p.held(a), 2, "two results came back");
    p.leave(a);
    assert!(!p.is_active(a));
    assert_eq!((p.queued(), p.held(a)), (8, 0), "the unfinished two go back");
    p.request(c, 8, 0);
    assert_eq!((p.queued(), p.held(c)), (0, 8));
}

#[test]
fn a_worker_that_lets_a_lease_expire_gets_nothing_until_it_answers() {
    let b = batch(1, 8);
    let reference = reference(&b);
    let mut pool = pool(&b, LeaseSettings { lease_deadline_ms: 100, ..LeaseSettings::default() });
    let hung = join(&mut pool, 2);
    let fine = join(&mut pool, 2);
    let first = pool.request(hung, 2, 0).remove(0);
    let expired = pool.expire(100);
    assert_eq!(
        expired,
        [Expired { lease: first.lease_id, worker: hung, deadline_ms: 100, newly_suspected: true }]
    );
    assert!(pool.is_suspect(hung) && !pool.is_active(hung));
    assert_eq!(pool.progress().suspected, 1);
    assert_eq!(pool.progress().workers, 1);
    // Asking again without having answered: nothing, however often.
    assert!(pool.request(hung, 2, 101).is_empty());
    assert!(pool.request(hung, 2, 5000).is_empty());
    // Meanwhile the other worker runs its episodes.
    let taken = pool.request(fine, 2, 101).remove(0);
    assert_eq!(taken.episodes, first.episodes);
    assert_eq!(pool.results(fine, &msg(fine, &taken, correct(&reference, &taken)), 110).accepted, 2);
    // A heartbeat (any message) ends the suspicion.
    assert!(pool.heard_from(hung));
    assert!(!pool.heard_from(hung), "once");
    assert!(pool.is_active(hung));
    let next = pool.request(hung, 2, 120).remove(0);
    assert_eq!(next.episodes.iter().map(|e| e.episode).collect::<Vec<_>>(), [2, 3]);
    // A second expiry of a worker that is already a suspect says so once.
    let late = pool.request(fine, 2, 120).remove(0);
    let both = pool.expire(10_000);
    assert_eq!(both.iter().filter(|e| e.newly_suspected).count(), 2);
    // Results clear a suspicion too, and late results still count.
    assert_eq!(pool.results(hung, &msg(hung, &next, correct(&reference, &next)), 10_001).accepted, 2);
    assert!(!pool.is_suspect(hung) && pool.is_suspect(fine));
    assert_eq!(pool.results(fine, &msg(fine, &late, correct(&reference, &late)), 10_002).accepted, 2);
    for _ in 0..4 {
        let Some(l) = pool.request(hung, 2, 10_003).pop() else { break };
        pool.results(hung, &msg(hung, &l, correct(&reference, &l)), 10_004);
    }
    assert_eq!(pool.into_results().unwrap(), reference);
}

#[test]
fn deadlines_adapt_to_observed_lease_durations_within_their_bounds() {
    let b = batch(4, 10);
    let reference = reference(&b);
    let settings = LeaseSettings {
        lease_deadline_ms: 30_000,
        min_lease_deadline_ms: 1000,
        deadline_multiple: 4,
        ..LeaseSettings::default()
    };
    let mut pool = pool(&b, settings);
    let w = join(&mut pool, 10);
    let stuck = join(&mut pool, 10);
    assert_eq!(pool.lease_deadline_ms(), 30_000, "nothing observed yet");
    // Granted before anything was observed: 30 s on paper.
    let early = pool.request(stuck, 10, 0).remove(0);
    assert_eq!(early.deadline_ms, 30_000);
    // Leases of 500 ms: the deadline becomes 4 × 500 ms.
    let mut now = 0;
    for _ in 0..2 {
        let l = pool.request(w, 10, now).remove(0);
        now += 500;
        pool.results(w, &msg(w, &l, correct(&reference, &l)), now);
    }
    assert_eq!(pool.lease_deadline_ms(), 2000);
    // A lease reported in parts counts once, when its last part arrives.
    let l = pool.request(w, 10, now).remove(0);
    let parts = correct(&reference, &l);
    pool.results(w, &msg(w, &l, parts[..5].to_vec()), now + 10_000);
    assert_eq!(pool.lease_deadline_ms(), 2000);
    pool.results(w, &msg(w, &l, parts[5..].to_vec()), now + 100);
    assert_eq!(pool.lease_deadline_ms(), 2000, "p95 of [100, 500, 500] × 4");
    // The early lease is due at the shorter adaptive deadline.
    let expired = pool.expire(1999);
    assert!(expired.is_empty());
    let expired = pool.expire(2000);
    assert_eq!(expired.len(), 1);
    assert_eq!((expired[0].worker, expired[0].deadline_ms), (stuck, 2000));
    // Fast leases: the floor holds; slow ones: the maximum holds.
    let mut fast = pool_with(&b, &settings_with(1000, 30_000), &reference, 10);
    assert_eq!(fast.lease_deadline_ms(), 1000);
    let slow = pool_with(&b, &settings_with(1000, 30_000), &reference, 20_000);
    assert_eq!(slow.lease_deadline_ms(), 30_000);
    let _ = fast.expire(u64::MAX);
}

fn settings_with(min: u64, max: u64) -> LeaseSettings {
    LeaseSettings { lease_deadline_ms: max, min_lease_deadline_ms: min, ..LeaseSettings::default() }
}

/// A pool in which one worker has reported three leases of `took` ms each.
fn pool_with(
    b: &EpisodeBatch,
    settings: &LeaseSettings,
    reference: &[EpisodeResult],
    took: u64,
) -> LeasePool {
    let mut pool = pool(b, settings.clone());
    let w = join(&mut pool, 10);
    for _ in 0..3 {
        let l = pool.request(w, 10, 0).remove(0);
        pool.results(w, &msg(w, &l, correct(reference, &l)), took);
    }
    pool
}

proptest::proptest! {
    #![proptest_config(proptest::test_runner::Config { cases: 64, ..Default::default() })]

    /// Whatever the observed durations, the deadline stays within its
    /// bounds, and a worker that let a lease expire is granted nothing
    /// until it is heard from.
    #[test]
    fn the_adaptive_deadline_is_bounded_and_suspects_get_no_work(
        took in proptest::collection::vec(0u64..100_000, 1..30),
        min in 1u64..5000,
        max in 1u64..60_000,
        multiple in 1u32..10,
    ) {
        let b = batch(1, 40);
        let reference = reference(&b);
        let settings = LeaseSettings {
            lease_deadline_ms: max,
            min_lease_deadline_ms: min,
            deadline_multiple: multiple,
            ..LeaseSettings::default()
        };
        let mut pool = pool(&b, settings);
        let w = join(&mut pool, 1);
        let hung = join(&mut pool, 1);
        let mut now = 0u64;
        for t in &took {
            let Some(l) = pool.request(w, 1, now).pop() else { break };
            now += t;
            pool.results(w, &msg(w, &l, correct(&reference, &l)), now);
            let d = pool.lease_deadline_ms();
            proptest::prop_assert!(d <= max && (d >= min || d == max), "{d} outside [{min}, {max}]");
        }
        if let Some(l) = pool.request(hung, 1, now).pop() {
            let expired = pool.expire(now + max);
            proptest::prop_assert!(expired.iter().any(|e| e.lease == l.lease_id && e.newly_suspected));
            proptest::prop_assert!(pool.request(hung, 1, now + max + 1).is_empty());
            pool.heard_from(hung);
            proptest::prop_assert!(pool.is_active(hung));
        }
    }
}

#[test]
fn results_with_another_learner_s_token_are_stale_and_change_nothing() {
    let b = batch(1, 2);
    let reference = reference(&b);
    let mut pool = pool(&b, LeaseSettings { lease_deadline_ms: 10, ..LeaseSettings::default() });
    let w = join(&mut pool, 2);
    let lease = pool.request(w, 2, 0).remove(0);
    pool.expire(10);
    assert!(pool.is_suspect(w));
    let mut foreign = msg(w, &lease, correct(&reference, &lease));
    foreign.learner_token = TOKEN + 1;
    assert_eq!(pool.results(w, &foreign, 11), ResultsOutcome { stale: 2, ..ResultsOutcome::default() });
    assert!(pool.is_suspect(w), "another learner's message is no sign of life for this one");
    assert_eq!(pool.progress().complete, 0);
    assert_eq!(pool.results(w, &msg(w, &lease, correct(&reference, &lease)), 12).accepted, 2);
    assert_eq!(pool.into_results().unwrap(), reference);
}

#[test]
fn a_task_spec_gives_the_shape_its_simulator_has() {
    for id in ["toy", "reaching", "reaching-1d", "table-tennis"] {
        let spec = curio_worker::task_spec(id).unwrap();
        assert_eq!(TaskShape::from(&spec), TaskShape::of(make_env(id).unwrap().as_ref()), "{id}");
    }
}

// ---------------------------------------------------------------- publishing

/// A LocalREPS-like batch: `trials` trials of `episodes` episodes, each
/// episode with its own policy; trial t's policies come after trial t-1's,
/// and trial 1 is one iteration ahead.
fn per_episode_batch(trials: u32, episodes: u64) -> EpisodeBatch {
    let mut specs = Vec::new();
    let mut policies = Vec::new();
    for trial in 0..trials {
        for episode in 0..episodes {
            specs.push(EpisodeSpec {
                trial,
                iteration: 2 + trial,
                episode,
                context: vec![0.1 * episode as f64 - 0.5, 0.2 * f64::from(trial) - 0.3],
                policy: policies.len() as u32,
                mode: ActionMode::Sample,
            });
            policies.push(gaussian(0.01 * policies.len() as f64));
        }
    }
    EpisodeBatch { seed: 23, policies, episodes: specs }
}

/// Leases a whole round to one worker of `capacity`, runs each lease as a
/// worker does (published snapshots looked up in the round's updates) and
/// returns the round's results with the leases.
fn run_round(b: &EpisodeBatch, publish: bool, capacity: u32) -> (Vec<EpisodeResult>, Vec<Lease>, LeasePool) {
    let mut pool = pool(b, LeaseSettings { publish_policies: publish, ..LeaseSettings::default() });
    let w = join(&mut pool, capacity);
    let mut runner = EpisodeRunner::new(make_env("toy").unwrap());
    let updates = pool.policy_updates().to_vec();
    let lookup = |id: &PolicyId| {
        updates
            .iter()
            .find(|u| (u.trial, u.iteration) == (id.trial, id.iteration))
            .and_then(|u| u.snapshots.get(id.index as usize).cloned())
    };
    let mut leases = Vec::new();
    while !pool.is_complete() {
        let granted = pool.request(w, capacity, 0);
        assert!(!granted.is_empty(), "the queue is not empty");
        for lease in granted {
            let results = runner.run_lease_part(&lease, 0..lease.episodes.len(), &lookup);
            assert!(results.iter().all(|r| r.outcome.is_ok()), "every policy was found");
            let out = pool.results(w, &msg(w, &lease, results), 1);
            assert_eq!(out.accepted, lease.episodes.len());
            leases.push(lease);
        }
    }
    (pool.take_results().unwrap(), leases, pool)
}

fn encoded_len(lease: &Lease) -> usize {
    curio_proto::codec::encode(&curio_proto::Message::Lease(lease.clone())).len()
}

#[test]
fn published_policies_give_the_inline_results_with_small_leases() {
    // How much smaller leases must get: a REPS-like lease loses its one
    // snapshot, a LocalREPS-like one a snapshot per episode.
    for (name, b, shrink) in
        [("one policy per trial", batch(2, 12), 0.8), ("per episode", per_episode_batch(2, 12), 0.4)]
    {
        let (inline, inline_leases, inline_pool) = run_round(&b, false, 5);
        assert!(inline_pool.policy_updates().is_empty(), "{name}: nothing published by default");
        assert!(
            inline_leases.iter().all(|l| l.policies.iter().all(|p| matches!(p, LeasePolicy::Inline(_)))),
            "{name}: inline by default"
        );
        let (published, leases, _) = run_round(&b, true, 5);
        assert_eq!(published, inline, "{name}: the same results");
        assert_eq!(published, reference(&b), "{name}: the in-process results");
        assert!(
            leases.iter().all(|l| l.policies.iter().all(|p| matches!(p, LeasePolicy::Published(_)))),
            "{name}: every lease names published policies"
        );
        let (small, big): (usize, usize) =
            (leases.iter().map(encoded_len).sum(), inline_leases.iter().map(encoded_len).sum());
        assert!(
            (small as f64) < shrink * big as f64,
            "{name}: leases are smaller: {small} against {big} bytes"
        );
    }
}

#[test]
fn a_round_publishes_one_update_per_trial_iteration_in_batch_order() {
    let mut b = per_episode_batch(2, 3);
    // Trial 0's episodes name policies 2, 0, 2 and one the batch lacks;
    // trial 1's name 3, 4, 5.
    b.episodes[0].policy = 2;
    b.episodes[1].policy = 0;
    b.episodes[2].policy = 99;
    b.episodes.push(EpisodeSpec { episode: 7, policy: 2, ..b.episodes[0].clone() });
    let publish = LeaseSettings { publish_policies: true, run_id: "r9".into(), ..LeaseSettings::default() };
    let mut pool = pool(&b, publish);
    let updates = pool.policy_updates();
    assert_eq!(updates.len(), 2);
    assert_eq!((updates[0].run_id.as_str(), updates[0].trial, updates[0].iteration), ("r9", 0, 2));
    assert_eq!(updates[0].snapshots, [b.policies[0].clone(), b.policies[2].clone()], "ascending, distinct");
    assert_eq!((updates[1].trial, updates[1].iteration), (1, 3));
    assert_eq!(updates[1].snapshots, b.policies[3..6].to_vec());
    let publication = updates[0].publication;
    assert!(updates.iter().all(|u| u.publication == publication), "one publication per round");
    assert_eq!(pool.policy_update(1, 3, publication), Some(&updates[1]));
    assert_eq!(pool.policy_update(1, 2, publication), None);
    assert_eq!(pool.policy_update(1, 3, publication ^ 1), None, "another round's update");
    assert_eq!(pool.round_iterations(), [(0, 2), (1, 3)]);

    let w = join(&mut pool, 8);
    let leases = pool.request(w, 8, 0);
    assert_eq!(leases.len(), 2);
    assert_eq!(
        leases[0].policies,
        [
            LeasePolicy::Published(PolicyId { trial: 0, iteration: 2, index: 1, publication }),
            LeasePolicy::Published(PolicyId { trial: 0, iteration: 2, index: 0, publication }),
        ]
    );
    assert_eq!(leases[0].episodes.iter().map(|e| e.policy).collect::<Vec<_>>(), [0, 1, 0]);
    assert_eq!(
        leases[1].policies,
        (0..3)
            .map(|index| LeasePolicy::Published(PolicyId { trial: 1, iteration: 3, index, publication }))
            .collect::<Vec<_>>()
    );
    let _ = pool.take_results();

    // Publishing applies to the rounds started after it is turned off.
    pool.set_publish_policies(false);
    for l in &leases {
        let results = correct(&reference(&b), l);
        let _ = pool.results(w, &msg(w, l, results), 1);
    }
    pool.take_results().unwrap();
    pool.start_round(batch(1, 2)).unwrap();
    assert!(pool.policy_updates().is_empty());
}

fn hardware_hello(capacity: u32, episode_ms: u64) -> Hello {
    Hello { hardware: true, episode_ms, worker_name: "arm".into(), ..hello(capacity) }
}

fn keys(lease: &Lease) -> Vec<u64> {
    lease.episodes.iter().map(|e| e.episode).collect()
}

#[test]
fn a_paused_worker_is_granted_nothing_keeps_its_leases_and_is_neither_gone_nor_suspect() {
    let b = batch(1, 8);
    let reference = reference(&b);
    let mut pool = pool(&b, LeaseSettings { lease_deadline_ms: 100, ..LeaseSettings::default() });
    let w = join(&mut pool, 2);
    let other = join(&mut pool, 2);
    let held = pool.request(w, 2, 0).remove(0);
    // A heartbeat without a reason from a running worker changes nothing.
    assert_eq!(pool.heartbeat(w, None, 10), None);
    // It pauses: nothing more for it, it keeps what it holds.
    let why = "needs the operator: reset the ball";
    assert_eq!(pool.heartbeat(w, Some(why), 20), Some(PauseChange::Paused { reason: why.into() }));
    assert_eq!(pool.paused_reason(w), Some(why));
    assert!(!pool.is_active(w) && !pool.is_suspect(w));
    assert!(pool.request(w, 2, 21).is_empty());
    let progress = pool.progress();
    assert_eq!((progress.workers, progress.paused, progress.suspected), (1, 1, 0));
    assert_eq!(pool.held(w), 2);
    // The same reason again is no news; heartbeats, five seconds apart,
    // keep its lease alive far past the 100 ms it was granted with (for the
    // 10 s hardware margin after each: a short deadline must not fall
    // between two heartbeats).
    let mut now = 20;
    for _ in 0..10 {
        now += 5000;
        assert_eq!(pool.heartbeat(w, Some(why), now), None);
        assert!(pool.expire(now).is_empty(), "at {now}");
    }
    assert_eq!(pool.held(w), 2);
    // The other worker takes the queued episodes, not the held ones.
    let taken = pool.request(other, 8, now).remove(0);
    assert_eq!(keys(&taken), [2, 3]);
    assert_eq!(pool.results(other, &msg(other, &taken, correct(&reference, &taken)), now).accepted, 2);
    // Another reason is news.
    let other_why = "operator pause (SIGUSR1)";
    assert_eq!(
        pool.heartbeat(w, Some(other_why), now),
        Some(PauseChange::Paused { reason: other_why.into() })
    );
    // It resumes: its lease's clock starts again, so the pause is not
    // counted against it.
    now += 50;
    assert_eq!(
        pool.heartbeat(w, None, now),
        Some(PauseChange::Resumed { reason: other_why.into(), paused_ms: now - 20 })
    );
    assert!(pool.is_active(w) && pool.paused_reason(w).is_none());
    assert!(pool.expire(now + 99).is_empty(), "due 100 ms after the resumption");
    assert_eq!(pool.results(w, &msg(w, &held, correct(&reference, &held)), now + 99).accepted, 2);
    assert!(!pool.request(w, 2, now + 100).is_empty(), "it gets work again");
    assert_eq!(pool.progress().paused, 0);
}

#[test]
fn a_paused_worker_that_falls_silent_or_dies_gives_its_leases_back() {
    let b = batch(1, 4);
    let settings =
        LeaseSettings { lease_deadline_ms: 100, hardware_margin_ms: 60, ..LeaseSettings::default() };
    let mut pool = pool(&b, settings);
    let silent = join(&mut pool, 2);
    let dies = join(&mut pool, 2);
    let l1 = pool.request(silent, 2, 0).remove(0);
    let l2 = pool.request(dies, 2, 0).remove(0);
    pool.heartbeat(silent, Some("paused"), 50);
    pool.heartbeat(dies, Some("paused"), 50);
    // Silent for the whole allowance after its last heartbeat: it expires.
    assert!(pool.expire(149).is_empty());
    let expired = pool.expire(150);
    assert_eq!(expired.iter().map(|e| e.lease).collect::<Vec<_>>(), [l1.lease_id, l2.lease_id]);
    assert_eq!(pool.queued(), 4);

    let mut pool = self::pool(&b, LeaseSettings::default());
    let w = join(&mut pool, 2);
    let l = pool.request(w, 2, 0).remove(0);
    pool.heartbeat(w, Some("paused"), 5);
    assert_eq!(pool.dead(w), [l.lease_id], "a paused worker that dies loses its leases");
    assert_eq!((pool.queued(), pool.progress().paused), (4, 0));
    assert_eq!(pool.heartbeat(w, None, 6), None, "a gone worker's heartbeat changes nothing");
}

#[test]
fn a_hardware_lease_is_due_after_its_declared_episodes_and_kept_alive_by_heartbeats() {
    let b = batch(1, 8);
    let reference = reference(&b);
    let settings = LeaseSettings {
        lease_deadline_ms: 100,
        min_lease_deadline_ms: 10,
        hardware_margin_ms: 1000,
        ..LeaseSettings::default()
    };
    let mut pool = pool(&b, settings);
    let robot = pool.hello(&hardware_hello(2, 3000), &shape()).unwrap().worker_id;
    let sim = join(&mut pool, 2);
    assert!(pool.is_hardware(robot) && !pool.is_hardware(sim));
    let lease = pool.request(robot, 2, 0).remove(0);
    assert_eq!(lease.deadline_ms, 2 * 3000 + 1000, "episode_ms × episodes + margin");
    // Simulator leases are quick: the adaptive deadline shrinks to 10 ms,
    // which does not apply to the robot's lease.
    for _ in 0..2 {
        let l = pool.request(sim, 2, 0).remove(0);
        pool.results(sim, &msg(sim, &l, correct(&reference, &l)), 1);
    }
    assert_eq!(pool.lease_deadline_ms(), 10);
    assert!(pool.expire(6999).is_empty());
    // Its heartbeats push the allowance forward: the robot keeps its lease
    // for as long as it lives, paused or not.
    pool.alive(robot, 6000);
    pool.heartbeat(robot, Some("operator pause"), 12_000);
    pool.heartbeat(robot, None, 18_000);
    assert!(pool.expire(24_999).is_empty());
    assert_eq!(pool.held(robot), 2);
    // It reports one episode: the allowance is for what it still holds.
    let parts = correct(&reference, &lease);
    pool.results(robot, &msg(robot, &lease, parts[..1].to_vec()), 20_000);
    pool.alive(robot, 20_000);
    assert!(pool.expire(24_999).is_empty(), "the earlier allowance stands");
    pool.results(robot, &msg(robot, &lease, parts[1..].to_vec()), 21_000);
    assert_eq!(pool.lease_deadline_ms(), 10, "a robot's lease does not teach the simulators' deadline");
    // Silent for a whole allowance: its lease expires like any other.
    let next = pool.request(robot, 2, 30_000).remove(0);
    let expired = pool.expire(30_000 + 7000);
    assert_eq!(expired.len(), 1);
    assert_eq!((expired[0].lease, expired[0].worker, expired[0].deadline_ms), (next.lease_id, robot, 7000));
}

#[test]
fn a_hardware_worker_without_an_episode_time_gets_the_default_and_loses_its_leases_when_gone() {
    let b = batch(1, 6);
    let mut pool = pool(&b, LeaseSettings::default());
    let robot = pool.hello(&hardware_hello(2, 0), &shape()).unwrap().worker_id;
    let sim = join(&mut pool, 6);
    let lease = pool.request(robot, 2, 0).remove(0);
    assert_eq!(lease.deadline_ms, 2 * 60_000 + 10_000);
    // Queued episodes are not protected: the simulator takes them.
    let taken = pool.request(sim, 4, 0).remove(0);
    assert_eq!(keys(&taken), [2, 3, 4, 5]);
    assert!(pool.request(sim, 6, 1).is_empty(), "the robot's episodes stay with it");
    assert_eq!(pool.leave(robot), [lease.lease_id]);
    assert_eq!(keys(&pool.request(sim, 6, 2).remove(0)), [0, 1], "gone, its episodes go to others");
}
