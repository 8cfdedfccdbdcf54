use curio_proto::{ActionMode, GaussianSnapshot};

use super::*;

fn policy(shift: f64) -> PolicySnapshot {
    PolicySnapshot::Gaussian(GaussianSnapshot {
        mean: vec![0.1 + shift, -0.2],
        chol: vec![0.4, 0.0, 0.1, 0.3],
    })
}

fn spec(episode: u64, context: Vec<f64>) -> EpisodeSpec {
    EpisodeSpec { trial: 1, iteration: 4, episode, context, policy: 0, mode: ActionMode::Sample }
}

fn result(episode: u64, reward: f64) -> EpisodeResult {
    EpisodeResult {
        trial: 1,
        iteration: 4,
        episode,
        action: vec![0.1 + 0.2, -1e-310],
        outcome: Ok(EpisodeOutcome { reward, diagnostics: vec![1.0 / 3.0] }),
    }
}

fn scratch(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("curio-journal-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn entries_read_back_bit_for_bit_and_fill_only_matching_episodes() {
    let dir = scratch("fill");
    let p = policy(0.0);
    let specs = [spec(0, vec![0.5, -0.0]), spec(1, vec![0.1, 0.2]), spec(2, vec![0.3, 0.3])];
    let mut w = Writer::new(&dir);
    assert!(!w.path().exists(), "nothing before the first entry");
    let failed = EpisodeResult {
        action: Vec::new(),
        outcome: Err(EpisodeFailure::Environment("the gripper slipped".into())),
        ..result(1, 0.0)
    };
    let entries = [
        Entry::new(RoundKind::Train, &specs[0], &p, &result(0, -0.1 - 0.2), "arm", "lab"),
        Entry::new(RoundKind::Train, &specs[1], &p, &failed, "arm", "lab"),
        // Run with another policy than the batch's.
        Entry::new(RoundKind::Train, &specs[2], &policy(1.0), &result(2, 1.0), "arm", "lab"),
    ];
    w.append(&entries).unwrap();
    let index = Index::read(&dir).unwrap();
    assert_eq!(index.len(), 3);
    let filled = index.fill(RoundKind::Train, &specs, std::slice::from_ref(&p), 2);
    assert_eq!(filled.results, [result(0, -0.1 - 0.2), failed], "bit for bit");
    assert_eq!(filled.to_run, [2], "the entry of another policy is not used");
    // Another round kind, or a context that differs in one bit (-0.0 and
    // 0.0 compare equal), is another episode.
    assert_eq!(index.fill(RoundKind::Eval, &specs, std::slice::from_ref(&p), 2).to_run, [0, 1, 2]);
    let zero = [spec(0, vec![0.5, 0.0])];
    assert_eq!(index.fill(RoundKind::Train, &zero, std::slice::from_ref(&p), 2).to_run, [0]);
    // A task of another action dimension does not take the action.
    assert_eq!(index.fill(RoundKind::Train, &specs[..1], std::slice::from_ref(&p), 3).to_run, [0]);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_torn_last_line_is_cut_off_and_bad_lines_and_repeats_are_skipped() {
    let dir = scratch("torn");
    let p = policy(0.0);
    let specs = [spec(0, vec![0.5, 0.5]), spec(1, vec![0.1, 0.2])];
    let mut w = Writer::new(&dir);
    let first = Entry::new(RoundKind::Eval, &specs[0], &p, &result(0, 1.5), "arm", "lab");
    let again = Entry { wall_time: 1.0, reward: Some(9.0), ..first.clone() };
    w.append(&[first, again]).unwrap();
    let path = dir.join(JOURNAL);
    let mut text = std::fs::read_to_string(&path).unwrap();
    text.push_str("{\"trial\": \"not a number\"}\n");
    let whole = text.len();
    let torn =
        serde_json::to_string(&Entry::new(RoundKind::Eval, &specs[1], &p, &result(1, 2.0), "arm", "lab"))
            .unwrap();
    text.push_str(&torn[..torn.len() / 2]);
    std::fs::write(&path, &text).unwrap();
    let index = Index::read(&dir).unwrap();
    assert_eq!(index.len(), 1, "the repeat, the bad line and the torn line are not entries");
    assert_eq!(std::fs::metadata(&path).unwrap().len() as usize, whole, "the torn line is cut off");
    let filled = index.fill(RoundKind::Eval, &specs, std::slice::from_ref(&p), 2);
    assert_eq!(filled.results, [result(0, 1.5)], "the first entry of a key counts");
    assert_eq!(filled.to_run, [1]);
    // Appending after the cut gives whole lines again.
    Writer::new(&dir)
        .append(&[Entry::new(RoundKind::Eval, &specs[1], &p, &result(1, 2.0), "arm", "lab")])
        .unwrap();
    assert_eq!(Index::read(&dir).unwrap().fill(RoundKind::Eval, &specs, &[p], 2).to_run, Vec::<usize>::new());
    assert!(Index::read(&scratch("none")).unwrap().is_empty(), "no journal, no entries");
    let _ = std::fs::remove_dir_all(&dir);
}

proptest::proptest! {
    #![proptest_config(proptest::test_runner::Config { cases: 256, ..Default::default() })]

    /// Every finite number survives the journal bit for bit.
    #[test]
    fn every_finite_number_reads_back_bit_for_bit(raw in proptest::collection::vec(proptest::num::u64::ANY, 4)) {
        let v: Vec<f64> = raw.iter().map(|&b| f64::from_bits(b)).map(|x| if x.is_finite() { x } else { 0.5 }).collect();
        let p = policy(0.0);
        let s = spec(0, vec![v[0], v[1]]);
        let r = EpisodeResult { action: vec![v[2], v[3]], ..result(0, v[1]) };
        let line = serde_json::to_string(&Entry::new(RoundKind::Train, &s, &p, &r, "arm", "lab")).unwrap();
        let back: Entry = serde_json::from_str(&line).unwrap();
        proptest::prop_assert_eq!(bits(&back.context), bits(&s.context));
        proptest::prop_assert_eq!(bits(&back.result().unwrap().action), bits(&r.action));
        proptest::prop_assert_eq!(back.reward.map(f64::to_bits), Some(v[1].to_bits()));
    }
}
